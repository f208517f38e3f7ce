"""The paper's system model (Section II), one pure vectorized numpy function per equation.

Every function broadcasts over numpy arrays and has no state. Units are SI unless the name
says otherwise (``_db``, ``_dbm``, ``_wh``).  ``docs/model.md`` maps each equation to its
function and records each reading of the paper that had to be chosen.

=====  ==========================================  ===========================
eq.    quantity                                      function
=====  ==========================================  ===========================
(1)    LoS probability, SNR, achievable rate c_u     :func:`los_probability`,
                                                     :func:`path_loss_db`,
                                                     :func:`snr`, :func:`achievable_rate`
(2)    hover time D*_k                               :func:`hover_time`
(3)    flying (air) speed under wind                 :func:`airspeed`
(4)    SLF propulsion energy                         :func:`slf_energy`
(5)    circular-flight energy                        :func:`circular_energy`
(6)    hit rate mu_k                                 :func:`hit_rate`
(7)    utility G (raw and normalised)                :func:`utility`,
                                                     :func:`normalised_utility`
(8d)   energy constraint e_k <= E                    :func:`energy_feasible`
=====  ==========================================  ===========================
"""

from __future__ import annotations

import numpy as np

SPEED_OF_LIGHT = 299_792_458.0
GRAVITY = 9.81


def dbm_to_watt(dbm):
    """Power in dBm to watts."""
    return 10.0 ** ((np.asarray(dbm, dtype=float) - 30.0) / 10.0)


def elevation_angle_deg(horizontal_m, altitude_m):
    """Elevation angle (degrees) from a ground user to the DBS."""
    return np.degrees(np.arctan2(altitude_m, horizontal_m))


def los_probability(elevation_deg, a, b, shifted=True):
    """Eq. (1): probability of a line-of-sight link.

    ``shifted=True`` is Al-Hourani's form ``1 / (1 + a exp(-b (theta - a)))`` with theta in
    degrees; ``shifted=False`` is the paper's literal ``1 / (1 + a exp(-b theta))`` (the
    ``varphi / (180/pi)`` factor of the paper times theta in radians is ``b`` times theta in
    degrees).
    """
    theta = np.asarray(elevation_deg, dtype=float)
    arg = theta - a if shifted else theta
    return 1.0 / (1.0 + a * np.exp(-b * arg))


def path_loss_db(distance_m, carrier_hz, excess_db):
    """Eq. (1): free-space path loss ``20 log10(4 pi f_c d / c)`` plus an excess loss zeta."""
    d = np.asarray(distance_m, dtype=float)
    return 20.0 * np.log10(4.0 * np.pi * carrier_hz * d / SPEED_OF_LIGHT) + excess_db


def snr(tx_power_w, noise_psd_w_per_hz, bandwidth_hz, path_loss_db_, power_ratio=True):
    """Eq. (1): ``gamma = P / (N0 B 10^(h/10))``.

    The paper writes ``10^(h/20)``; a path loss in dB is a power ratio, so the default is
    ``h/10``.  ``power_ratio=False`` gives the literal ``h/20`` (every user near 100 dB SNR).
    """
    div = 10.0 if power_ratio else 20.0
    return tx_power_w / (noise_psd_w_per_hz * bandwidth_hz * 10.0 ** (np.asarray(path_loss_db_) / div))


def achievable_rate(p_los, snr_los, snr_nlos, bandwidth_hz):
    """Eq. (1): ``c_u = b_LoS B log2(1 + g_LoS) + (1 - b_LoS) B log2(1 + g_NLoS)`` in bit/s."""
    p_los = np.asarray(p_los, dtype=float)
    return bandwidth_hz * (p_los * np.log2(1.0 + snr_los) + (1.0 - p_los) * np.log2(1.0 + snr_nlos))


def hover_time(max_transfer_s, cluster_radius_m, ground_speed):
    """Eq. (2): ``D*_k = max(max_u D_u - 2 d_r / V, 0)``.

    ``max_transfer_s`` is ``max_{u in U*_k} b_u / c_u`` (0 where nobody is served).
    """
    return np.maximum(np.asarray(max_transfer_s, dtype=float) - 2.0 * cluster_radius_m / ground_speed, 0.0)


def airspeed(ground_speed, wind_speed, rho):
    """Eq. (3): ``V_a = sqrt(V_g^2 + v_w^2 + 2 V_g v_w cos(rho))``.

    ``rho`` is the angle between the DBS heading and the direction the wind blows *from*, so
    a head wind (rho = 0) raises the airspeed needed to hold the ground speed, a tail wind
    lowers it.  :func:`wind_angle` gives rho from vectors.
    """
    vg = np.asarray(ground_speed, dtype=float)
    vw = np.asarray(wind_speed, dtype=float)
    sq = vg * vg + vw * vw + 2.0 * vg * vw * np.cos(rho)
    return np.sqrt(np.maximum(sq, 0.0))


def wind_angle(heading_xy, wind_uv):
    """Angle rho of eq. (3) between a heading and the wind's from-direction, vectorized.

    ``heading_xy`` and ``wind_uv`` have a last axis of size 2.  Returns ``(rho, |wind|)``.
    """
    h = np.asarray(heading_xy, dtype=float)
    w = np.asarray(wind_uv, dtype=float)
    hn = np.linalg.norm(h, axis=-1)
    wn = np.linalg.norm(w, axis=-1)
    dot = -(h * w).sum(axis=-1)  # from-direction is -w
    with np.errstate(invalid="ignore", divide="ignore"):
        cos = np.where((hn > 0) & (wn > 0), dot / (hn * wn), 1.0)
    return np.arccos(np.clip(cos, -1.0, 1.0)), wn


def propulsion_power(airspeed_, c1, c2):
    """Fixed-wing straight-level propulsion power ``c1 V^3 + c2 / V`` (Zeng-Zhang), in W."""
    va = np.maximum(np.asarray(airspeed_, dtype=float), 1e-6)
    return c1 * va**3 + c2 / va


def slf_energy(cluster_radius_m, distance_m, ground_speed, airspeed_, c1, c2):
    """Eq. (4): ``e_SLF = (2 d_r / V + d / V) (c1 V_a^3 + c2 / V_a)`` in J.

    Time uses the ground speed V the DBS holds; power uses the airspeed of eq. (3).  For the
    final leg home there is no cluster to cross: pass ``cluster_radius_m = 0``.
    """
    t = (2.0 * np.asarray(cluster_radius_m, dtype=float) + np.asarray(distance_m, dtype=float)) / ground_speed
    return t * propulsion_power(airspeed_, c1, c2)


def circular_energy(hover_s, ground_speed, circle_radius_m, c1, c2):
    """Eq. (5): ``e_CIR = D* [(c1 + c2 / (g^2 r^2)) V^3 + c2 / V]`` in J."""
    v = float(ground_speed)
    power = (c1 + c2 / (GRAVITY**2 * circle_radius_m**2)) * v**3 + c2 / v
    return np.asarray(hover_s, dtype=float) * power


def hit_rate(served_count, total_requesting):
    """Eq. (6): ``mu_k = |served users of cluster k| / |users requesting in [0, T]|``."""
    total = np.asarray(total_requesting, dtype=float)
    return np.divide(served_count, total, out=np.zeros(np.broadcast(served_count, total).shape), where=total > 0)


def utility(weights, hit_rates, k_max):
    """Eq. (7): ``G = sum_k w_k mu_k / K`` with K the fixed maximum number of clusters."""
    return (np.asarray(weights) * np.asarray(hit_rates)).sum(axis=-1) / k_max


def normalised_utility(weights, served_per_cluster, requesting_per_cluster):
    """Eq. (7) normalised to [0, 1]: ``sum_k w_k served_k / sum_k w_k n_k``.

    Equal to ``G`` divided by its value when every requesting user is served.
    """
    w = np.asarray(weights, dtype=float)
    num = (w * np.asarray(served_per_cluster, dtype=float)).sum(axis=-1)
    den = (w * np.asarray(requesting_per_cluster, dtype=float)).sum(axis=-1)
    return np.divide(num, den, out=np.zeros(np.broadcast(num, den).shape), where=den > 0)


def energy_feasible(energy_used_j, energy_to_return_j, capacity_j):
    """Constraint (8d): the energy used so far plus the energy to fly home within E."""
    return np.asarray(energy_used_j) + np.asarray(energy_to_return_j) <= capacity_j * (1 + 1e-12)
