"""Forecasting requests not yet announced: the math of a predictor's view (one home).

A recurring request pattern (``users.peak_pattern = "recurring"``): in each flight, cluster
k's users request around a peak ``p_k = mu_k + eta``, ``eta ~ N(0, J_k^2)`` (flight-to-flight
jitter), each at ``t_u = p_k + eps``, ``eps ~ N(0, S_k^2)`` (spread within the flight), and a
request is announced an exponential lead ``~ Exp(L)`` before ``t_u``.  A predictor that has
learned ``(mu, J, S, n)`` per cluster (:class:`Pattern`; the twin estimates it from the
reports of past flights, twin/predictor.py) and holds the requests announced by its
information time ``s`` forecasts the others:

* this flight's peak, given the ``m`` announced times of the cluster (mean ``xbar``): the
  normal posterior ``N(mu_post, v_post)`` with precision ``1/J^2 + m/S^2`` (the announced
  requests are read as a sample of the flight's requests; they are its earliest ones when
  ``s`` is before the peak, which biases ``mu_post`` early: the truncation below corrects
  much of it);
* an unannounced request's time: ``N(mu_post, v_post + S^2)``, seen from ``s``: only times
  ``t`` that could still be unannounced count, with the weight ``1 - exp(-(t - s) / L)`` (the
  chance its lead has not yet begun);
* the expected number of the ``n - m`` unannounced requests in a window ``[a, b]``:
  ``(n - m) G(a, b) / G(s, inf)`` with ``G`` the weighted normal mass, in closed form
  (:func:`weighted_mass`).

Everything is vectorized over flat arrays of evaluations (one per episode and cluster).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import log_ndtr, ndtr


@dataclass(frozen=True)
class Pattern:
    """A learned request pattern, per cluster: typical peak ``mu`` (s), flight-to-flight
    jitter ``jitter`` (s), within-flight ``spread`` (s), users ``users``; and the mean
    announcement lead ``lead`` (s)."""

    mu: np.ndarray
    jitter: np.ndarray
    spread: np.ndarray
    users: np.ndarray
    lead: float

    @classmethod
    def of_world(cls, sc, world) -> "Pattern":
        """The pattern a world was drawn from (its typical peaks; what the generator of a
        synthetic world knows of it)."""
        p = cls.of_scenario(sc)
        return cls(np.asarray(world.typical, float), p.jitter, p.spread, p.users, p.lead)

    @classmethod
    def of_scenario(cls, sc) -> "Pattern":
        """The pattern a scenario defines (what a perfect predictor would have learned)."""
        from .world import typical_peaks

        C, U = sc.clusters.count, sc.users.count
        users = np.full(C, U // C, dtype=float)
        users[: U % C] += 1
        u = sc.users
        jitter = u.peak_jitter_s if u.peak_pattern == "recurring" else 0.8 * sc.dbs.horizon_s / np.sqrt(12.0)
        mu = typical_peaks(sc) if u.peak_pattern == "recurring" else np.full(C, 0.5 * sc.dbs.horizon_s)
        return cls(mu=np.asarray(mu, float), jitter=np.full(C, float(jitter)), spread=np.full(C, float(u.peak_spread_s)),
                   users=users, lead=float(u.announce_lead_s))


def posterior(mu, jitter, spread, m, sum_x):
    """This flight's peak given ``m`` announced times summing to ``sum_x``: (mean, variance)."""
    j2 = np.maximum(np.asarray(jitter, float) ** 2, 1e-6)
    s2 = np.maximum(np.asarray(spread, float) ** 2, 1e-6)
    prec = 1.0 / j2 + m / s2
    return (mu / j2 + sum_x / s2) / prec, 1.0 / prec


def weighted_mass(a, b, s, mean, sd, lead):
    """``G(a, b) = int_a^b N(t; mean, sd^2) (1 - exp(-(t - s) / lead)) dt`` for ``a >= s``
    (``lead`` 0: the weight is 1), elementwise; ``b`` may be ``inf``."""
    a = np.maximum(a, s)
    b = np.maximum(b, a)
    za, zb = (a - mean) / sd, (b - mean) / sd
    plain = ndtr(zb) - ndtr(za)
    lead = np.asarray(lead, dtype=float)
    if not np.any(lead > 0):
        return plain
    # int N(t) exp(-(t - s)/L) dt = exp((s - mean)/L + sd^2/(2 L^2)) [Phi((t - mean + sd^2/L)/sd)]
    safe = np.where(lead > 0, lead, 1.0)
    shift = sd / safe
    log_k = (s - mean) / safe + 0.5 * shift * shift
    hi, lo = log_ndtr(zb + shift), log_ndtr(za + shift)
    # exp(log_k) (Phi(hi) - Phi(lo)), computed in logs so a large log_k does not overflow
    with np.errstate(over="ignore", invalid="ignore"):
        diff = np.exp(log_k + hi) * -np.expm1(np.minimum(lo - hi, 0.0))
    diff = np.where(lead > 0, np.nan_to_num(diff, nan=0.0, posinf=0.0), 0.0)
    return np.clip(plain - diff, 0.0, None)


def expected_unannounced(n_left, mean, var_peak, spread, s, lead, a, b):
    """Expected number of the ``n_left`` requests not announced by ``s`` whose time falls in
    ``[a, b]`` (elementwise), given the peak's posterior ``N(mean, var_peak)``."""
    sd = np.sqrt(np.maximum(var_peak + np.asarray(spread, float) ** 2, 1e-6))
    total = weighted_mass(s, np.inf, s, mean, sd, lead)
    part = weighted_mass(a, b, s, mean, sd, lead)
    return np.where(total > 1e-12, n_left * part / np.maximum(total, 1e-12), 0.0)


__all__ = ["Pattern", "posterior", "weighted_mass", "expected_unannounced"]
